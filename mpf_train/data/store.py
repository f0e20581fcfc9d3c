"""The on-disk store: memory-mapped, atomically written, cached under a key of its config.

Layout: ``<root>/<name>-<key>/`` holds ``manifest.json`` and one folder per split with
``.npy`` arrays. All recordings of a split are packed into flat pools so that a batch of
samples from many recordings is gathered in one vectorised step:

- ``track [rows, 4]`` float32 ``x, y, heading, speed``: one span of rows per agent, from its
  first to its last present frame (NaN rows where it is absent inside the span; speed NaN
  where unknown), so the size is linear in the agent-steps, not frames x agents. Positions
  are relative to the float64 offset of the recording's map (``maps[m, OX:OY + 1]``), so
  float32 keeps millimetres also at UTM coordinates; lane points and the lane grid use the
  same offset, and samples (agent frame) never see it.
- ``agent_span [agents, 3]`` int64 ``FIRST, LEN, ROW`` (split-global agent index
  ``g = rec[r, AGENT_OFF] + a``): agent g's frame t is row ``ROW + t - FIRST`` when
  ``0 <= t - FIRST < LEN`` (:func:`track_rows`).
- ``rec [R, 5]`` int64: ``T, A, AGENT_OFF, MAP, FRAME_OFF``.
- ``agent_extent [agents, 2]``, ``agent_type [agents]`` (split-global agent index).
- ``frame_ptr``/``frame_agents``/``frame_xy``: per recording frame, the agents present
  (CSR, agents ascending) and their positions (float32, map-relative), for neighbour queries.
- ``samples [S, 3]`` int32 ``(recording, agent, t)``, sorted, so an agent's consecutive
  samples are adjacent (only of the recording's target agents, ``RawRecording.target``; every
  agent where the source marks none); ``episodes [E, 2]`` int64 ``(first sample, length)``.
- lanes of every map: ``lane_points [Ls, P, 3]``, ``lane_speed [Ls]``, ``lane_width [Ls]``,
  ``lane_succ [Ls, S]`` (pool indices), ``lane_side [Ls, 2]`` the neighbouring segments on the
  right and the left (pool indices, -1 none; :func:`mpf_train.data.lanes.lane_neighbours`),
  ``lane_id [Ls]`` the source lane of each segment (split-global lane index); ``maps [n, 10]`` float64 ``SEG_OFF, N_SEG, X0, Y0,
  CELL, NX, NY, GRID_OFF, OX, OY`` (grid origin relative to the map offset ``OX, OY``, world
  metres); ``grid_cand [cells, C]`` (pool indices, -1 padding).
- ``track_lane_change [rows]`` bool: at this track row the agent is on a neighbouring lane of
  the one it was on at the previous frame (:mod:`mpf_train.data.lane_changes`).

The cache key covers the source's description, the store parameters, :data:`STORE_VERSION`
and a hash of the source code of the modules that build the store (this module, ``raw``,
``lanes``, ``lane_changes``, ``layout`` and the source's own module), so a change of that
code builds a new store.

Writing happens in a temporary folder that is renamed into place only once complete, with the
manifest (shapes, dtypes, CRC32 of every file) written last; a store whose manifest is
missing, unreadable or disagrees with any file is rebuilt, never used.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mpf_train.atomic import fsync_path, fsync_tree
from mpf_train.data.layout import A_COL, AGENT_OFF, FRAME_OFF, MAP_COL, SPAN_FIRST, SPAN_LEN, SPAN_ROW, T_COL  # noqa: F401 (re-exported)
from mpf_train.data.lanes import build_grid, coarse_lane_points, lane_candidates, lane_neighbours, segment_lanes
from mpf_train.data.lane_changes import samples_lane_changes, track_lane_changes
from mpf_train.data.raw import DataError, RawLanes, SplitData, Source

log = logging.getLogger(__name__)

STORE_VERSION = 3


class CorruptStoreError(RuntimeError):
    """A store on disk is partial or corrupt (the message names the file): proven by its content
    (a malformed manifest, a checksum, shape or dtype mismatch, a missing file, another store
    version). Only this error makes :func:`get_or_build` rebuild a store."""


class StoreReadError(OSError):
    """A store file could not be read for a reason that says nothing about its content (no
    permission, too many open files, an I/O error): the store is left as it is, never rebuilt."""


def _read_error(fpath: Path, exc: OSError) -> StoreReadError:
    err = StoreReadError(exc.errno, f"could not read the store file {fpath} ({type(exc).__name__}: {exc.strerror or exc}); "
                                    "the store is left as it is (this is not a sign of corruption: fix the cause and rerun)")
    return err


@dataclass
class StoreParams:
    """Store-side parameters (part of the cache key).

    history_steps: H past steps besides the current one (H + 1 = 5 -> 2 s at 0.5 s).
    horizon: T future steps a sample must have (8 -> 4 s).
    min_history_steps: past steps a sample's agent must be observed for (>= 1 gives a velocity).
    max_episode_len: episodes longer than this are cut into consecutive pieces (counted).
    segment_length, lane_points, max_successors: lane segmentation (m, P, S).
    lane_radius, lane_forward_offset: lanes within ``lane_radius`` of the point
        ``lane_forward_offset`` metres ahead of the agent are candidates for its sample.
    grid_cell, grid_candidates: lane grid cell (m) and candidates per cell.
    max_speed: a step between two consecutive frames faster than this (m/s) is a glitch: the
        frame it lands on is dropped (the track continues after it), counted as
        ``frames_dropped_at_jumps`` in the statistics.
    """

    history_steps: int = 4
    horizon: int = 8
    min_history_steps: int = 1
    max_episode_len: int = 40
    segment_length: float = 20.0
    lane_points: int = 10
    max_successors: int = 4
    lane_radius: float = 50.0
    lane_forward_offset: float = 15.0
    grid_cell: float = 10.0
    grid_candidates: int = 64
    max_speed: float = 100.0

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.history_steps < 0 or self.min_history_steps < 0:
            raise DataError(f"invalid store params: {self}")
        if self.min_history_steps > self.history_steps:
            raise DataError(f"min_history_steps ({self.min_history_steps}) > history_steps ({self.history_steps})")
        if self.max_episode_len < 1 or self.lane_points < 2 or self.segment_length <= 0 or not self.max_speed > 0:
            raise DataError(f"invalid store params: {self}")


def code_hash(source=None) -> str:
    """SHA-256 of the source code of the modules that build a store: ``raw``, ``lanes``,
    ``lane_changes``, ``layout``, this module, and the module that defines ``type(source)``
    (read from their files, so an edited file changes the hash even before a restart re-imports
    it)."""
    import sys

    mods = {__name__, "mpf_train.data.raw", "mpf_train.data.lanes", "mpf_train.data.lane_changes", "mpf_train.data.layout"}
    if source is not None:
        mods.add(type(source).__module__)
    h = hashlib.sha256()
    for m in sorted(mods):
        f = getattr(sys.modules.get(m), "__file__", None)
        h.update(m.encode())
        if f and os.path.isfile(f):
            with open(f, "rb") as fh:
                h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


def cache_key(description: dict, params: StoreParams, code: str = "") -> str:
    blob = json.dumps({"v": STORE_VERSION, "code": code, "source": description, "params": asdict(params)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 24):
            crc = zlib.crc32(chunk, crc)
    return crc


def _map_offset(lanes: RawLanes) -> np.ndarray:
    """The float64 offset ``(x, y)`` of a map: the centre of its lanes' bounding box, rounded
    to whole metres (a shifted copy of a map gets exactly the shifted offset)."""
    pts = np.concatenate([np.asarray(p, dtype=np.float64) for p in lanes.polylines], 0)
    return np.round(0.5 * (pts.min(0) + pts.max(0)))


def _shifted(lanes: RawLanes, offset: np.ndarray) -> RawLanes:
    return RawLanes(ids=lanes.ids, polylines=[np.asarray(p, dtype=np.float64) - offset for p in lanes.polylines],
                    speed_limit=lanes.speed_limit, width=lanes.width, successors=lanes.successors, fallbacks=lanes.fallbacks)


def _pack_split(data: SplitData, params: StoreParams, progress=None) -> tuple[dict[str, np.ndarray], dict, dict]:
    """Pack one split into arrays + names + statistics (memory linear in the agent-steps): the
    maps' lanes and grids (:func:`_pack_maps`), every recording's track rows and index
    (:func:`_pack_tracks`, ``progress`` updated once per recording), the episodes
    (:func:`_episodes`), then the split's statistics (:func:`_split_stats`)."""
    maps = _pack_maps(data, params)
    tracks = _pack_tracks(data, maps, params, progress)
    samples_arr = np.concatenate(tracks.samples, 0)
    episodes, n_runs = _episodes(samples_arr, params.max_episode_len)
    arrays = _split_arrays(maps, tracks, samples_arr, episodes)
    arrays["track_lane_change"] = track_lane_changes(arrays)
    stats = _split_stats(data, arrays, maps, tracks, n_runs, params)
    names = {"recordings": tracks.rec_names, "agents": tracks.agent_names, "maps": maps.names, "dt": data.recordings[0].dt}
    return arrays, names, stats


# ---- a split's maps
@dataclass
class _MapPools:
    """The lanes of a split's maps as pieces of the pooled arrays (see the module doc), one per
    map in ``names`` order (sorted): ``offsets`` (float64 ``(x, y)``, m), ``rows`` (the
    ``maps`` rows), ``points [Ls, P, 3]`` (map-relative m, rad), ``speed``, ``width [Ls]``
    (m/s, m), ``succ [Ls, S]`` and ``grids [cells, C]`` (int32 pool indices, -1 none);
    ``lanes`` / ``segments``: the split's totals; ``fallbacks``: summed counts."""

    names: list[str]
    offsets: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    points: list = field(default_factory=list)
    speed: list = field(default_factory=list)
    width: list = field(default_factory=list)
    succ: list = field(default_factory=list)
    side: list = field(default_factory=list)
    lane_id: list = field(default_factory=list)
    grids: list = field(default_factory=list)
    lanes: int = 0
    segments: int = 0
    fallbacks: dict = field(default_factory=dict)


def _split_map_names(data: SplitData) -> list[str]:
    """The sorted names of the maps the split's recordings use; an error when the split has
    no recording or the source did not provide one of them."""
    if not data.recordings:
        raise DataError("a split has no recordings")
    map_names = sorted({r.map_name for r in data.recordings})
    missing = [m for m in map_names if m not in data.maps]
    if missing:
        raise DataError(f"recordings refer to maps that the source did not provide: {missing}")
    return map_names


def _pack_maps(data: SplitData, params: StoreParams) -> _MapPools:
    """Validate each map, cut its lanes into segments and build its lane grid, positions
    relative to the map's float64 offset (:func:`_map_offset`); segment and grid indices are
    offset into the split's pools."""
    pools = _MapPools(names=_split_map_names(data))
    fallbacks = pools.fallbacks
    seg_off = grid_off = 0
    for name in pools.names:
        lanes = data.maps[name]
        lanes.validate(f"map {name!r}")
        off = _map_offset(lanes)
        pools.offsets.append(off)
        segs = segment_lanes(_shifted(lanes, off), params.segment_length, params.lane_points, params.max_successors)
        grid = build_grid(segs.points, params.lane_radius, params.grid_cell, params.grid_candidates)
        side, side_counts = lane_neighbours(segs, lanes.ids, grid, getattr(lanes, "neighbors", None))
        n = len(segs.points)
        pools.points.append(segs.points)
        pools.speed.append(segs.speed_limit)
        pools.width.append(segs.width)
        pools.succ.append(np.where(segs.succ >= 0, segs.succ + seg_off, -1).astype(np.int32))
        pools.side.append(np.where(side >= 0, side + seg_off, -1).astype(np.int32))
        pools.lane_id.append((segs.lane_index + pools.lanes).astype(np.int32))
        pools.grids.append(np.where(grid.cand >= 0, grid.cand + seg_off, -1).astype(np.int32))
        pools.rows.append([seg_off, n, grid.origin[0], grid.origin[1], grid.cell, grid.shape[0], grid.shape[1], grid_off,
                           off[0], off[1]])
        seg_off += n
        grid_off += len(grid.cand)
        pools.lanes += len(lanes)
        pools.segments += n
        for k, v in lanes.fallbacks.items():
            fallbacks[k] = fallbacks.get(k, 0) + int(v)
        fallbacks["successor_links_truncated"] = fallbacks.get("successor_links_truncated", 0) + segs.succ_truncated
        for k, v in side_counts.items():
            fallbacks[k] = fallbacks.get(k, 0) + v
    return pools


# ---- a split's tracks (one span of rows per agent) and index
@dataclass
class _TrackPools:
    """Per-recording pieces of a split's track pools and index (see the module doc), in
    recording order: ``tracks [rows_r, 4]`` float32, ``spans [A_r, 3]`` int64 (``FIRST, LEN,
    ROW``), ``rec_rows`` (the ``rec`` rows), ``extents [A_r, 2]``, ``types [A_r]``,
    ``frame_ptrs [T_r + 1]``, ``frame_agents [n_r]``, ``frame_xys [n_r, 2]``, ``samples [S_r, 3]``
    int32; the agents' and recordings' names; the offsets of the next recording in the pools
    (``row_off`` track rows, ``agent_off`` agents, ``frame_off`` frames, ``fa_off``
    agent-steps) and the counts that go into the statistics."""

    tracks: list = field(default_factory=list)
    spans: list = field(default_factory=list)
    rec_rows: list = field(default_factory=list)
    extents: list = field(default_factory=list)
    types: list = field(default_factory=list)
    frame_ptrs: list = field(default_factory=list)
    frame_agents: list = field(default_factory=list)
    frame_xys: list = field(default_factory=list)
    samples: list = field(default_factory=list)
    agent_names: list = field(default_factory=list)
    rec_names: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    row_off: int = 0
    agent_off: int = 0
    frame_off: int = 0
    fa_off: int = 0
    one_sample_tracks: int = 0
    dropped_at_jumps: int = 0
    unknown_speed: int = 0


def _pack_tracks(data: SplitData, maps: _MapPools, params: StoreParams, progress=None) -> _TrackPools:
    """Validate every recording (one ``dt`` per split) and append its pieces to the pools."""
    pools = _TrackPools()
    map_id = {name: i for i, name in enumerate(maps.names)}
    for r, rec in enumerate(data.recordings):
        rec.validate()
        if abs(rec.dt - data.recordings[0].dt) > 1e-9:
            raise DataError(f"recording {rec.name!r}: dt {rec.dt} differs from {data.recordings[0].dt} in the same split")
        m = map_id[rec.map_name]
        _pack_recording(pools, r, rec, m, maps.offsets[m], params)
        if progress is not None:
            progress.update(1)
    return pools


def _pack_recording(pools: _TrackPools, r: int, rec, map_index: int, offset: np.ndarray, params: StoreParams) -> None:
    """Append recording ``r`` (positions made relative to its map's ``offset``, m) to the pools:
    its track spans, samples (of its target agents), per-frame agents (all), extents and
    types, names and counts."""
    Tr, Ar = rec.num_frames, rec.num_agents
    t, a, xy, h, v = rec.steps()  # sorted by agent, then frame; xy float64 world
    xy = xy - offset
    t, a, xy, h, v, dropped = _drop_jumps(t, a, xy, h, v, params.max_speed * rec.dt)
    pools.dropped_at_jumps += dropped
    n = len(t)
    pools.unknown_speed += int(np.isnan(v).sum())
    trk, span, cnt = _track_spans(t, a, xy, h, v, Ar, pools.row_off)
    pools.tracks.append(trk)
    pools.spans.append(span)
    samples = _sample_index(r, t, a, params.min_history_steps, params.horizon)
    if rec.target is not None:  # neighbour-only agents get no samples (and so no episodes)
        samples = samples[np.asarray(rec.target, dtype=bool)[samples[:, 1]]]
    pools.samples.append(samples)
    ptr, agents, agents_xy = _frame_index(t, a, xy, Tr, pools.fa_off)
    pools.frame_ptrs.append(ptr)
    pools.frame_agents.append(agents)
    pools.frame_xys.append(agents_xy)
    pools.rec_rows.append([Tr, Ar, pools.agent_off, map_index, pools.frame_off])
    pools.extents.append(rec.extent.astype(np.float32))
    pools.types.append(rec.agent_type.astype(np.int8))
    pools.agent_names.extend(rec.agent_ids)
    pools.rec_names.append(rec.name)
    pools.one_sample_tracks += int((cnt == 1).sum())
    for k, c in rec.counts.items():
        pools.counts[k] = pools.counts.get(k, 0) + (float(c) if isinstance(c, float) else int(c))  # sums (sumo_*_sum) stay floats
    pools.row_off += len(trk)
    pools.agent_off += Ar
    pools.frame_off += Tr + 1
    pools.fa_off += n


def _drop_jumps(t: np.ndarray, a: np.ndarray, xy: np.ndarray, h: np.ndarray, v: np.ndarray, max_step: float):
    """Glitches: drop each agent-step reached from the agent's previous frame by more than
    ``max_step`` m (``max_speed * dt``). ``t, a [n]`` frame and agent (sorted by agent, then
    frame), ``xy [n, 2]`` m, ``h, v [n]``; returns the kept steps and the number dropped."""
    jump = np.zeros(len(t), dtype=bool)
    jump[1:] = (a[1:] == a[:-1]) & (t[1:] == t[:-1] + 1) & (
        np.linalg.norm(np.diff(xy, axis=0), axis=-1) > max_step)
    dropped = int(jump.sum())
    if jump.any():
        keep = ~jump
        t, a, xy, h, v = t[keep], a[keep], xy[keep], h[keep], v[keep]
    return t, a, xy, h, v, dropped


def _track_spans(t: np.ndarray, a: np.ndarray, xy: np.ndarray, h: np.ndarray, v: np.ndarray, Ar: int, row_off: int):
    """One span of track rows per agent, from its first to its last present frame: agent g's
    frame f is row ``span_row[g] + f - first[g]``. ``t, a [n]`` (sorted by agent, then frame),
    ``xy [n, 2]`` m, ``h [n]`` rad, ``v [n]`` m/s; ``Ar`` agents; ``row_off``: the pool row of
    the recording's first row. Returns ``trk [rows, 4]`` float32 (``x, y, heading, speed``,
    NaN rows where absent), ``span [Ar, 3]`` (``first, length, span_row``) and the agent-steps
    per agent ``cnt [Ar]``."""
    cnt = np.bincount(a, minlength=Ar)
    start = np.cumsum(cnt) - cnt
    has = cnt > 0
    first = np.zeros(Ar, dtype=np.int64)
    length = np.zeros(Ar, dtype=np.int64)
    first[has] = t[start[has]]
    length[has] = t[start[has] + cnt[has] - 1] - first[has] + 1
    span_row = row_off + np.cumsum(length) - length
    trk = np.full((int(length.sum()), 4), np.nan, dtype=np.float32)
    rows = span_row[a] - row_off + t - first[a]
    trk[rows, 0:2] = xy
    trk[rows, 2] = h
    trk[rows, 3] = v
    return trk, np.stack((first, length, span_row), -1), cnt


def _sample_index(r: int, t: np.ndarray, a: np.ndarray, hmin: int, T: int) -> np.ndarray:
    """The samples ``[S, 3]`` int32 ``(r, agent, t)`` of recording ``r``: agent-steps (``t, a
    [n]``, sorted by agent, then frame) with ``hmin`` past and ``T`` future frames in their
    run of consecutive frames."""
    n = len(t)
    brk = np.ones(n, dtype=bool)
    brk[1:] = (a[1:] != a[:-1]) | (t[1:] != t[:-1] + 1)
    run_start = np.nonzero(brk)[0]
    run_id = np.cumsum(brk) - 1
    run_len = np.diff(np.append(run_start, n))
    pos = np.arange(n) - run_start[run_id]
    valid = (pos >= hmin) & (run_len[run_id] - pos >= T + 1)
    return np.stack((np.full(int(valid.sum()), r), a[valid], t[valid]), -1).astype(np.int32)


def _frame_index(t: np.ndarray, a: np.ndarray, xy: np.ndarray, Tr: int, fa_off: int):
    """Per frame, the agents present (CSR, agents ascending): ``ptr [Tr + 1]`` (offset by
    ``fa_off``, the pool index of the recording's first agent-step), ``agents [n]`` int32 and
    their positions ``xy [n, 2]`` float32 (map-relative m)."""
    order = np.lexsort((a, t))
    ptr = fa_off + np.concatenate([[0], np.cumsum(np.bincount(t, minlength=Tr))])
    return ptr, a[order].astype(np.int32), xy[order].astype(np.float32)


# ---- a split's episodes, arrays and statistics
def _episodes(samples_arr: np.ndarray, max_episode_len: int) -> tuple[np.ndarray, int]:
    """Episodes: maximal runs of consecutive samples of one agent (``samples_arr [S, 3]``,
    sorted), cut at ``max_episode_len``. Returns ``episodes [E, 2]`` int64 ``(first sample,
    length)`` and the number of runs before the cuts."""
    if not len(samples_arr):
        return np.zeros((0, 2), dtype=np.int64), 0
    s = samples_arr.astype(np.int64)
    brk = np.ones(len(s), dtype=bool)
    brk[1:] = (s[1:, 0] != s[:-1, 0]) | (s[1:, 1] != s[:-1, 1]) | (s[1:, 2] != s[:-1, 2] + 1)
    run_id = np.cumsum(brk) - 1
    run_start = np.nonzero(brk)[0]
    pos_in_run = np.arange(len(s)) - run_start[run_id]
    ep_brk = brk | (pos_in_run % max_episode_len == 0)
    ep_start = np.nonzero(ep_brk)[0]
    ep_len = np.diff(np.concatenate([ep_start, [len(s)]]))
    return np.stack((ep_start, ep_len), -1).astype(np.int64), len(run_start)


def _split_arrays(maps: _MapPools, tracks: _TrackPools, samples_arr: np.ndarray, episodes: np.ndarray) -> dict[str, np.ndarray]:
    """The split's arrays (see the module doc), in the order they are written; the track
    pieces are released once pooled."""
    span_arr = np.concatenate(tracks.spans, 0).astype(np.int64)
    track_all = np.concatenate(tracks.tracks, 0)
    tracks.tracks = []
    return {
        "track": track_all,
        "agent_span": span_arr,
        "rec": np.asarray(tracks.rec_rows, dtype=np.int64),
        "agent_extent": np.concatenate(tracks.extents, 0),
        "agent_type": np.concatenate(tracks.types, 0),
        "frame_ptr": np.concatenate(tracks.frame_ptrs, 0).astype(np.int64),
        "frame_agents": np.concatenate(tracks.frame_agents, 0),
        "frame_xy": np.concatenate(tracks.frame_xys, 0),
        "samples": samples_arr,
        "episodes": episodes,
        "lane_points": np.concatenate(maps.points, 0),
        "lane_speed": np.concatenate(maps.speed, 0),
        "lane_width": np.concatenate(maps.width, 0),
        "lane_succ": np.concatenate(maps.succ, 0),
        "lane_side": np.concatenate(maps.side, 0),
        "lane_id": np.concatenate(maps.lane_id, 0),
        "maps": np.asarray(maps.rows, dtype=np.float64),
        "grid_cand": np.concatenate(maps.grids, 0),
    }


def _sample_stats(arrays: dict[str, np.ndarray], params: StoreParams) -> tuple[float, int, int]:
    """Over the samples: mean known speed at t (m/s, NaN without one), samples without a lane
    segment near them (:func:`_samples_without_lanes`) and agents with at least one sample."""
    samples_arr, rec_arr = arrays["samples"], arrays["rec"]
    if not len(samples_arr):
        return float("nan"), 0, 0
    st = arrays["track"][track_rows(arrays, samples_arr[:, 0].astype(np.int64), samples_arr[:, 1].astype(np.int64),
                                    samples_arr[:, 2].astype(np.int64))[0]]
    sp = st[:, 3][np.isfinite(st[:, 3])]
    mean_speed = float(sp.mean()) if len(sp) else float("nan")
    no_lane = _samples_without_lanes(st, rec_arr[samples_arr[:, 0], MAP_COL], arrays, params)
    agents_with = int(len(np.unique(samples_arr[:, 0].astype(np.int64) << 32 | samples_arr[:, 1])))
    return mean_speed, no_lane, agents_with


def _split_stats(data: SplitData, arrays: dict[str, np.ndarray], maps: _MapPools, tracks: _TrackPools, n_runs: int,
                 params: StoreParams) -> dict:
    """The split's statistics (the manifest's ``stats``), the sources' counts and the maps'
    fallbacks last."""
    mean_speed, no_lane, agents_with = _sample_stats(arrays, params)
    episodes = arrays["episodes"]
    return {
        "recordings": len(data.recordings),
        "agents": int(tracks.agent_off),
        "agents_with_samples": agents_with,
        "agent_steps": int(tracks.fa_off),
        "track_rows": int(len(arrays["track"])),
        "scenes": int(len(arrays["samples"])),
        "episodes": int(len(episodes)),
        "episodes_cut_at_max_len": int(len(episodes) - n_runs),
        "lanes": int(maps.lanes),
        "lane_segments": int(maps.segments),
        "mean_speed": mean_speed,
        "samples_without_lanes": int(no_lane),
        "grid_cells_saturated": int((arrays["grid_cand"][:, -1] >= 0).sum()),
        **_lane_change_stats(arrays, params),
        "one_sample_tracks": int(tracks.one_sample_tracks),
        "frames_dropped_at_jumps": int(tracks.dropped_at_jumps),
        "agent_steps_unknown_speed": int(tracks.unknown_speed),
        "duration_s": float(sum(max(r.num_frames - 1, 0) for r in data.recordings) * data.recordings[0].dt),
        **tracks.counts,
        **maps.fallbacks,
    }


def _lane_change_stats(arrays: dict[str, np.ndarray], params: StoreParams) -> dict[str, int]:
    """Real lane changes (:mod:`mpf_train.data.lane_changes`): agent-steps onto a neighbouring
    lane, the agents with one, and the scenes whose agent changes lanes within the horizon."""
    flags = arrays["track_lane_change"]
    span = arrays["agent_span"]
    per_agent = np.bincount(np.repeat(np.arange(len(span)), span[:, SPAN_LEN]), weights=flags, minlength=len(span))
    scenes = samples_lane_changes(arrays, np.arange(len(arrays["samples"])), params.horizon) if len(arrays["samples"]) else []
    return {"lane_change_steps": int(flags.sum()), "agents_changing_lanes": int((per_agent > 0).sum()),
            "scenes_changing_lanes": int(np.sum(scenes))}


def track_rows(arrays, r: np.ndarray, a: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``track`` for recording ``r``, agent ``a`` (recording-local), frame ``t`` (int64
    arrays that broadcast together) and whether that frame lies in the agent's span (rows of
    frames outside it are clipped into the span; their values must be masked)."""
    span = arrays["agent_span"][arrays["rec"][r, AGENT_OFF] + a]
    k = t - span[..., SPAN_FIRST]
    inside = (k >= 0) & (k < span[..., SPAN_LEN])
    row = span[..., SPAN_ROW] + np.clip(k, 0, np.maximum(span[..., SPAN_LEN] - 1, 0))
    return np.minimum(row, max(len(arrays["track"]) - 1, 0)), inside


def _samples_without_lanes(state: np.ndarray, map_idx: np.ndarray, arrays: dict, params: StoreParams, chunk: int = 32768) -> int:
    """Samples that get no lane segment: none within ``lane_radius`` of their query point,
    by the same test as the sample assembly (``mpf_train.data.samples``)."""
    coarse = coarse_lane_points(arrays["lane_points"], params.segment_length)
    missing = 0
    for a in range(0, len(state), chunk):  # bounded memory; vectorised within the chunk
        _, _, dq, ok = lane_candidates(state[a : a + chunk], map_idx[a : a + chunk], arrays["maps"], arrays["grid_cand"], coarse, params)
        missing += int((~(ok & (dq <= params.lane_radius**2)).any(1)).sum())
    return missing


# ---------------------------------------------------------------------------- disk I/O
def _write_store(final: Path, description: dict, params: StoreParams, splits: dict[str, SplitData]) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}-{time.time_ns()}"
    tmp.mkdir()
    published = False
    try:
        manifest = {"version": STORE_VERSION, "code": code_hash(), "source": description, "params": asdict(params), "splits": {}}
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(d.recordings) for d in splits.values()), desc=f"store {final.name}", unit="recording",
                   mininterval=1.0, disable=None)  # disable=None: no bar when not a TTY
        for split, data in splits.items():
            bar.set_postfix_str(f"packing {split}: {sum(len(r.agent_ids) for r in data.recordings):,} tracks", refresh=False)
            arrays, names, stats = _pack_split(data, params, bar)
            d = tmp / split
            d.mkdir()
            files = {}
            for name in list(arrays):
                arr = arrays.pop(name)  # freed once written
                path = d / f"{name}.npy"
                np.save(path, np.ascontiguousarray(arr))
                files[name] = {"shape": list(arr.shape), "dtype": str(arr.dtype), "crc32": _crc32(path)}
                del arr
            with open(d / "names.json", "w") as f:
                json.dump(names, f)
            files["names.json"] = {"crc32": _crc32(d / "names.json")}
            manifest["splits"][split] = {"files": files, "stats": stats}
        with open(tmp / "manifest.json.part", "w") as f:
            json.dump(manifest, f, indent=1, default=float)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp / "manifest.json.part", tmp / "manifest.json")
        fsync_tree(tmp)  # every file and folder on disk before the rename publishes the store
        if final.exists():  # a corrupt leftover (get_or_build holds the lock): replace it
            shutil.rmtree(final)
        os.rename(tmp, final)
        published = True
        fsync_path(final.parent)
    except OSError as exc:
        if published:
            raise OSError(exc.errno, f"the store {final} is written and published, but the fsync of its folder failed "
                                     f"({exc.strerror or exc}): its rename may not survive a power loss") from exc
        raise OSError(exc.errno, f"could not write the store {final} ({exc.strerror or exc}); nothing was published "
                                 "(its temporary folder is removed; other stores are untouched)") from exc
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


class StoreSplit:
    """Memory-mapped arrays of one split (opened lazily, picklable for DataLoader workers)."""

    def __init__(self, path: Path, files: dict, stats: dict, params: StoreParams) -> None:
        self.path = Path(path)
        self.files = files
        self.stats = stats
        self.params = params
        self._arrays: dict[str, np.ndarray] | None = None
        self._names: dict | None = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_arrays"] = None  # workers re-open the memory maps instead of copying them
        return state

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            # plain ndarray views of the memory maps: gathers from them skip np.memmap's per-call overhead
            self._arrays = {k: np.load(self.path / f"{k}.npy", mmap_mode="r").view(np.ndarray)
                            for k in self.files if k != "names.json"}
        return self._arrays

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    @property
    def names(self) -> dict:
        if self._names is None:
            with open(self.path / "names.json") as f:
                self._names = json.load(f)
        return self._names

    @property
    def dt(self) -> float:
        return float(self.names["dt"])

    @property
    def num_samples(self) -> int:
        return int(self.files["samples"]["shape"][0])

    @property
    def num_episodes(self) -> int:
        return int(self.files["episodes"]["shape"][0])


ARRAY_NAMES = (
    "track", "agent_span", "rec", "agent_extent", "agent_type", "frame_ptr", "frame_agents", "frame_xy", "samples", "episodes",
    "lane_points", "lane_speed", "lane_width", "lane_succ", "lane_side", "lane_id", "maps", "grid_cand", "track_lane_change",
)


def _check_file(fpath: Path, meta: dict, verify: bool) -> None:
    """:class:`CorruptStoreError` when the content proves ``fpath`` corrupt or missing,
    :class:`StoreReadError` when the system cannot read it (an ``OSError`` with an errno other
    than "no such file": EACCES, EMFILE, EIO, ...)."""
    try:
        present = fpath.is_file()
    except OSError as exc:  # e.g. no permission to search its folder
        raise _read_error(fpath, exc) from exc
    if not present:
        raise CorruptStoreError(f"{fpath} is missing")
    if "shape" in meta:
        try:
            arr = np.load(fpath, mmap_mode="r")
        except FileNotFoundError as exc:
            raise CorruptStoreError(f"{fpath} is missing") from exc
        except OSError as exc:
            if exc.errno is not None:  # the system failed, not the content
                raise _read_error(fpath, exc) from exc
            raise CorruptStoreError(f"{fpath} is unreadable: {exc}") from exc
        except Exception as exc:  # numpy's format errors (bad header, truncated data, a pickle)
            raise CorruptStoreError(f"{fpath} is unreadable: {exc}") from exc
        if list(arr.shape) != meta["shape"] or str(arr.dtype) != meta["dtype"]:
            raise CorruptStoreError(f"{fpath}: shape/dtype {arr.shape}/{arr.dtype} != manifest {meta['shape']}/{meta['dtype']}")
    if verify:
        try:
            crc = _crc32(fpath)
        except FileNotFoundError as exc:
            raise CorruptStoreError(f"{fpath} is missing") from exc
        except OSError as exc:
            raise _read_error(fpath, exc) from exc
        if crc != meta["crc32"]:
            raise CorruptStoreError(f"{fpath}: checksum mismatch (corrupt file)")


class Store:
    """An opened store: ``store.split("train")`` gives a :class:`StoreSplit`."""

    def __init__(self, path: Path, manifest: dict) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self.params = StoreParams(**manifest["params"])

    @property
    def split_names(self) -> list[str]:
        return list(self.manifest["splits"])

    def split(self, name: str) -> StoreSplit:
        if name not in self.manifest["splits"]:
            raise KeyError(f"store {self.path} has no split {name!r}; it has {self.split_names}")
        info = self.manifest["splits"][name]
        return StoreSplit(self.path / name, info["files"], info["stats"], self.params)

    def stats(self) -> dict[str, dict]:
        return {k: v["stats"] for k, v in self.manifest["splits"].items()}

    @classmethod
    def open(cls, path: Path, verify: bool = True) -> "Store":
        """Open and check a store; raise :class:`CorruptStoreError` naming what is wrong when
        its content proves it partial or corrupt, :class:`StoreReadError` (an ``OSError``)
        naming the file and the cause when a file cannot be read for another reason (no
        permission, too many open files, an I/O error), which says nothing about the store."""
        path = Path(path)
        mpath = path / "manifest.json"
        try:
            with open(mpath) as f:
                manifest = json.load(f)
        except FileNotFoundError as exc:
            raise CorruptStoreError(f"{mpath} is missing (partial store)") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptStoreError(f"{mpath} is unreadable: {exc}") from exc
        except OSError as exc:
            raise _read_error(mpath, exc) from exc
        try:
            if manifest.get("version") != STORE_VERSION:
                raise CorruptStoreError(f"{mpath}: store version {manifest.get('version')} != {STORE_VERSION}")
            StoreParams(**manifest["params"])
            splits = manifest["splits"]
            for split, info in splits.items():
                files = info["files"]
                absent = (set(ARRAY_NAMES) | {"names.json"}) - set(files)
                if absent:
                    raise CorruptStoreError(f"{mpath}: split {split!r} lists no {sorted(absent)}")
                for name, meta in files.items():
                    _check_file(path / split / (name if name.endswith(".json") else f"{name}.npy"), meta, verify)
                info["stats"]["scenes"]
        except CorruptStoreError:
            raise
        except (KeyError, TypeError, AttributeError, ValueError) as exc:  # not OSError: see _check_file
            raise CorruptStoreError(f"{mpath} is malformed ({type(exc).__name__}: {exc})") from exc
        return cls(path, manifest)


def store_path(root: str | Path, name: str, description: dict, params: StoreParams, code: str = "") -> Path:
    return Path(root) / f"{name}-{cache_key(description, params, code)}"


def get_or_build(source: Source, root: str | Path, params: StoreParams | None = None, verify: bool = True, name: str | None = None) -> Store:
    """Open the cached store for ``source`` + ``params``, building (or rebuilding) it if needed.

    Opening an existing store takes a shared lock (processes, e.g. DDP ranks, open it at the
    same time); building takes the exclusive lock (one builder; the others wait, then open
    it). ``verify`` checks every file's CRC32 (the data module does so once per node). Only a
    :class:`CorruptStoreError` (proven corruption) rebuilds a store; a :class:`StoreReadError`
    (permission, too many open files, I/O) propagates and the store is kept."""
    params = params or StoreParams()
    description = source.describe()
    name = name or str(getattr(source, "name", description.get("source", "data")))
    path = store_path(root, name, description, params, code_hash(source))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_SH)
        if path.exists():
            try:
                return Store.open(path, verify=verify)
            except CorruptStoreError as exc:
                log.warning("rebuilding corrupt store: %s", exc)
        fcntl.flock(lock, fcntl.LOCK_EX)  # one builder per store; others wait, then open it
        if path.exists():
            try:  # built (or repaired) by another process while this one waited
                return Store.open(path, verify=verify)
            except CorruptStoreError as exc:
                log.warning("rebuilding corrupt store: %s", exc)
                shutil.rmtree(path, ignore_errors=True)
        for stale in path.parent.glob(f".{path.name}.tmp-*"):  # left by a killed builder
            shutil.rmtree(stale, ignore_errors=True)
        t0 = time.perf_counter()
        log.info("building store %s (cached for later runs)", path)
        splits = source.build()
        _write_store(path, description, params, splits)
        del splits
        log.info("built store %s in %.1f s", path, time.perf_counter() - t0)
        return Store.open(path, verify=False)
