"""Lane maps as fixed-size segments, and a grid that finds the segments near a point fast.

Each lane polyline is cut into ``ceil(length / segment_length)`` equal pieces, each resampled
to ``P`` points (x, y, heading). Successors link piece k to piece k + 1 of the same lane and
the last piece to the first piece of each successor lane. Each piece also knows its neighbours,
the pieces of the lanes beside it that drive the same way (:func:`lane_neighbours`). A uniform grid (``cell`` metres)
stores, per cell, up to ``C`` candidate segments nearest to the cell centre among those
within ``radius + cell / sqrt(2)``, so an exact query within ``radius`` of any point of the
cell only looks at ``C`` candidates.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from mpf_train.data.raw import RawLanes

# columns of a store's per-map row ``maps [n, 10]`` (float64): segment offset and count, grid
# origin (relative to the map offset), cell size, grid shape, grid offset, the map's float64
# world offset (every stored position of the map is relative to it)
SEG_OFF, N_SEG, X0, Y0, CELL, NX, NY, GRID_OFF, OX, OY = range(10)


@dataclass
class LaneSegments:
    """``points [Ls, P, 3]`` (x, y, heading), ``speed_limit [Ls]``, ``width [Ls]``,
    ``succ [Ls, S]`` (segment index, -1 none), ``lane_index [Ls]`` (source lane),
    ``succ_truncated``: number of successor links dropped because a lane had more than S."""

    points: np.ndarray
    speed_limit: np.ndarray
    width: np.ndarray
    succ: np.ndarray
    lane_index: np.ndarray
    succ_truncated: int


def _resample(poly: np.ndarray, n_pieces: int, P: int) -> np.ndarray:
    """``[n, 2]`` polyline -> ``[n_pieces, P, 2]`` equal arc-length pieces."""
    d = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d)])
    total = s[-1]
    u = np.linspace(0.0, 1.0, P)
    q = (np.arange(n_pieces)[:, None] + u[None]) / n_pieces * total
    if total <= 0:
        return np.broadcast_to(poly[0], (n_pieces, P, 2)).copy()
    x = np.interp(q, s, poly[:, 0])
    y = np.interp(q, s, poly[:, 1])
    return np.stack((x, y), -1)


def segment_lanes(lanes: RawLanes, segment_length: float, P: int, S: int) -> LaneSegments:
    pts, lane_idx, first = [], [], []
    for i, poly in enumerate(lanes.polylines):
        poly = np.asarray(poly, dtype=np.float64)
        length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
        n = max(1, int(np.ceil(length / segment_length - 1e-9)))
        xy = _resample(poly, n, P)
        d = np.gradient(xy, axis=1)
        heading = np.arctan2(d[..., 1], d[..., 0])
        degenerate = np.linalg.norm(d, axis=-1) < 1e-6
        if degenerate.any():  # zero-length piece: use the polyline's overall direction
            v = poly[-1] - poly[0]
            heading[degenerate] = np.arctan2(v[1], v[0])
        first.append(len(lane_idx))
        pts.append(np.concatenate((xy, heading[..., None]), -1))
        lane_idx.extend([i] * n)
    points = np.concatenate(pts, 0).astype(np.float32)
    lane_index = np.asarray(lane_idx, dtype=np.int32)
    Ls = len(lane_index)
    succ = np.full((Ls, S), -1, dtype=np.int32)
    truncated = 0
    nxt = np.arange(1, Ls + 1)
    same_lane = np.zeros(Ls, dtype=bool)
    same_lane[:-1] = lane_index[1:] == lane_index[:-1]
    succ[same_lane, 0] = nxt[same_lane]
    last = np.nonzero(~same_lane)[0]
    for seg in last:
        targets = [first[j] for j in lanes.successors[lane_index[seg]]]
        truncated += max(0, len(targets) - S)
        succ[seg, : min(S, len(targets))] = targets[:S]
    return LaneSegments(
        points=points,
        speed_limit=np.asarray(lanes.speed_limit, dtype=np.float32)[lane_index],
        width=np.asarray(lanes.width, dtype=np.float32)[lane_index],
        succ=succ,
        lane_index=lane_index,
        succ_truncated=truncated,
    )


@dataclass
class LaneGrid:
    """``origin (x0, y0)``, ``cell`` (m), ``shape (nx, ny)``, ``cand [nx * ny, C]`` segment
    indices (nearest to the cell centre first, -1 padding)."""

    origin: np.ndarray
    cell: float
    shape: tuple[int, int]
    cand: np.ndarray


def build_grid(points: np.ndarray, radius: float, cell: float, C: int) -> LaneGrid:
    xy = points[..., :2].astype(np.float64)
    lo = xy.reshape(-1, 2).min(0) - radius - cell
    hi = xy.reshape(-1, 2).max(0) + radius + cell
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()
    reach = radius + cell * np.sqrt(0.5)
    seg_lo = xy.min(1) - reach
    seg_hi = xy.max(1) + reach
    i0 = np.floor((seg_lo - lo) / cell).astype(int)
    i1 = np.floor((seg_hi - lo) / cell).astype(int)
    counts = (i1[:, 0] - i0[:, 0] + 1) * (i1[:, 1] - i0[:, 1] + 1)
    seg_of = np.repeat(np.arange(len(xy)), counts)
    # enumerate cells of each segment's box without a Python loop over cells
    offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    w = np.repeat(i1[:, 1] - i0[:, 1] + 1, counts)
    cx = np.repeat(i0[:, 0], counts) + offs // w
    cy = np.repeat(i0[:, 1], counts) + offs % w
    centre = lo + (np.stack((cx, cy), -1) + 0.5) * cell
    dist = np.full(len(seg_of), np.inf)
    chunk = 1 << 18
    for a in range(0, len(seg_of), chunk):  # bounded memory, vectorised within the chunk
        sl = slice(a, a + chunk)
        dist[sl] = np.linalg.norm(xy[seg_of[sl]] - centre[sl, None], axis=-1).min(-1)
    keep = dist <= reach
    cell_id = (cx * ny + cy)[keep]
    seg_of, dist = seg_of[keep], dist[keep]
    order = np.lexsort((dist, cell_id))
    cell_id, seg_of = cell_id[order], seg_of[order]
    starts = np.searchsorted(cell_id, cell_id, side="left")
    rank = np.arange(len(cell_id)) - starts
    ok = rank < C
    cand = np.full((nx * ny, C), -1, dtype=np.int32)
    cand[cell_id[ok], rank[ok]] = seg_of[ok]
    return LaneGrid(origin=lo.astype(np.float64), cell=float(cell), shape=(int(nx), int(ny)), cand=cand)


def min_last(a: np.ndarray) -> np.ndarray:
    """``a.min(-1)`` for a short last axis (NumPy reduces short trailing axes slowly)."""
    out = np.minimum(a[..., 0], a[..., 1])
    for i in range(2, a.shape[-1]):
        np.minimum(out, a[..., i], out=out)
    return out


def coarse_lane_points(lane_points: np.ndarray, segment_length: float) -> np.ndarray:
    """``[Ls, Q, 2]`` lane points at most ~5 m apart (ends included): distances to them are
    within ~2.5 m of the exact ones, enough for a radius test and a nearest-first order."""
    n = lane_points.shape[1]
    stride = max(1, int(5.0 // (segment_length / max(n - 1, 1))))
    idx = np.unique(np.r_[np.arange(0, n, stride), n - 1])
    return np.ascontiguousarray(lane_points[:, idx, :2], dtype=np.float32)


def lane_candidates(cur: np.ndarray, map_idx: np.ndarray, maps: np.ndarray, grid_cand: np.ndarray, coarse: np.ndarray, sp):
    """Grid candidates of each agent's lane query point.

    ``cur [B, >=3]`` world (x, y, heading); returns ``cand [B, C]`` (pool indices, 0 where
    unused), their coarse points ``[B, C, Q, 2]``, ``dq [B, C]`` squared distance from the
    query point ``lane_forward_offset`` ahead, and ``ok [B, C]`` (a real candidate).
    """
    m = maps[map_idx]
    q = cur[:, :2] + sp.lane_forward_offset * np.stack((np.cos(cur[:, 2]), np.sin(cur[:, 2])), -1)
    cx = np.floor((q[:, 0] - m[:, X0]) / m[:, CELL]).astype(np.int64)
    cy = np.floor((q[:, 1] - m[:, Y0]) / m[:, CELL]).astype(np.int64)
    nxy = m[:, [NX, NY]].astype(np.int64)
    inside = (cx >= 0) & (cy >= 0) & (cx < nxy[:, 0]) & (cy < nxy[:, 1])
    cell = np.clip(m[:, GRID_OFF].astype(np.int64) + np.clip(cx, 0, None) * nxy[:, 1] + np.clip(cy, 0, None), 0, len(grid_cand) - 1)
    cand = grid_cand[cell].astype(np.int64)
    ok = (cand >= 0) & inside[:, None]
    cand = np.where(ok, cand, 0)
    pts = coarse[cand]
    dqx = pts[..., 0] - q[:, None, None, 0].astype(np.float32)
    dqy = pts[..., 1] - q[:, None, None, 1].astype(np.float32)
    return cand, pts, min_last(dqx * dqx + dqy * dqy), ok


# ---- lane topology: the neighbours of every segment (the lanes beside it, same direction)
RIGHT, LEFT = 0, 1  # columns of ``lane_side [Ls, 2]``
_SUMO_LANE_ID = re.compile(r"^(.+)_(\d+)$")
NEIGHBOUR_SPACING = (0.6, 1.5)  # a neighbour's centre lies these fractions of the mean lane width away
NEIGHBOUR_MAX_HEADING = 0.35  # rad, between a segment and its neighbour at the segment's middle


def sumo_lane_neighbours(ids: list[str]) -> np.ndarray | None:
    """Lane-level neighbours ``[Lr, 2]`` (right, left; lane index, -1 none) from SUMO lane ids
    ``<edge>_<index>``: the lanes of one edge are neighbours in index order, index 0 the
    rightmost. ``None`` when the ids do not follow that scheme (every id ``<edge>_<index>``, the
    indices of each edge exactly ``0 .. n - 1``, and some edge with two lanes or more)."""
    edges: dict[str, dict[int, int]] = {}
    for i, lane_id in enumerate(ids):
        m = _SUMO_LANE_ID.match(lane_id)
        if m is None:
            return None
        edges.setdefault(m.group(1), {})[int(m.group(2))] = i
    if not any(len(e) > 1 for e in edges.values()) or any(sorted(e) != list(range(len(e))) for e in edges.values()):
        return None
    out = np.full((len(ids), 2), -1, dtype=np.int64)
    for lanes in edges.values():
        for k, i in lanes.items():
            out[i, RIGHT] = lanes.get(k - 1, -1)
            out[i, LEFT] = lanes.get(k + 1, -1)
    return out


def _side_geometry(points: np.ndarray, width: np.ndarray, rows: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For the segments ``rows [n]`` and their candidates ``cand [n, C]`` (segment indices, -1 none): the
    signed lateral offset (m, positive left) of the candidate's centre line from segment i's
    middle point, and whether the candidate is a neighbour there: the middle point projects onto
    its interior, the headings agree within :data:`NEIGHBOUR_MAX_HEADING` and the offset lies
    within :data:`NEIGHBOUR_SPACING` of the two lanes' mean width."""
    P = points.shape[1]
    mid = points[rows, P // 2].astype(np.float64)  # [n, 3]
    c = np.where(cand >= 0, cand, 0)
    poly = points[c].astype(np.float64)  # [n, C, P, 3]
    a, b = poly[..., :-1, :2], poly[..., 1:, :2]
    seg = b - a
    rel = mid[:, None, None, :2] - a
    len2 = np.maximum((seg * seg).sum(-1), 1e-12)
    t_raw = (rel * seg).sum(-1) / len2
    t = np.clip(t_raw, 0.0, 1.0)
    foot = a + t[..., None] * seg
    dist = np.linalg.norm(mid[:, None, None, :2] - foot, axis=-1)  # [n, C, P - 1]
    j = dist.argmin(-1)[..., None]
    tj, traw = np.take_along_axis(t, j, -1)[..., 0], np.take_along_axis(t_raw, j, -1)[..., 0]
    sj, rj = np.take_along_axis(seg, j[..., None], -2)[..., 0, :], np.take_along_axis(rel, j[..., None], -2)[..., 0, :]
    cross = sj[..., 0] * rj[..., 1] - sj[..., 1] * rj[..., 0]
    lateral = np.sign(cross) * np.take_along_axis(dist, j, -1)[..., 0]  # the middle point, left of the candidate: > 0
    last = P - 2
    inside = ~(((j[..., 0] == 0) & (traw < 0)) | ((j[..., 0] == last) & (traw > 1)))
    ha = np.take_along_axis(poly[..., :-1, 2], j, -1)[..., 0]
    hb = np.take_along_axis(poly[..., 1:, 2], j, -1)[..., 0]
    dh = np.angle(np.exp(1j * (hb - ha)))
    heading = ha + tj * dh
    aligned = np.abs(np.angle(np.exp(1j * (heading - mid[:, None, 2])))) <= NEIGHBOUR_MAX_HEADING
    offset = -lateral  # the candidate's centre relative to the segment (positive left)
    half = 0.5 * (width[rows, None] + width[c])
    lo, hi = NEIGHBOUR_SPACING
    ok = (cand >= 0) & (c != rows[:, None]) & inside & aligned & (np.abs(offset) >= lo * half) & (np.abs(offset) <= hi * half)
    return offset, ok


def _nearest_side(offset: np.ndarray, ok: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """``[Ls, 2]`` (right, left): per side the neighbour candidate nearest to the segment, -1 none."""
    out = np.full((len(cand), 2), -1, dtype=np.int64)
    for col, sign in ((RIGHT, -1.0), (LEFT, 1.0)):
        d = np.where(ok & (sign * offset > 0), np.abs(offset), np.inf)
        k = d.argmin(-1)
        hit = np.isfinite(d[np.arange(len(d)), k])
        out[hit, col] = cand[hit, k[hit]]
    return out


def lane_neighbours(segs: LaneSegments, ids: list[str], grid: LaneGrid,
                    neighbors: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """The neighbours of every segment: ``side [Ls, 2]`` (right, left; segment index, -1 none) and
    counts for the statistics.

    Lane-level neighbours come from the map where it has them (``neighbors [Lr, 2]``: each lane's
    left and right neighbour lane, -1 none; ``lane_neighbour_links_from_map``), else from lane
    ids that follow SUMO's scheme (:func:`sumo_lane_neighbours`; ``..._from_ids``): segment k of
    lane i has as neighbour the piece of the neighbouring lane at the same fraction of its
    length, kept when the geometry agrees (:func:`_side_geometry`: parallel, about one lane
    width away; ``lane_neighbour_links_rejected`` counts those that do not). Other maps have no
    lane topology: a segment's neighbour is the nearest segment among its grid cell's candidates
    that passes the same geometric test on that side (``lane_neighbour_links_geometric``)."""
    points, Ls = segs.points, len(segs.points)
    counts = {"lane_neighbour_links_from_map": 0, "lane_neighbour_links_from_ids": 0, "lane_neighbour_links_rejected": 0,
              "lane_neighbour_links_geometric": 0}
    if neighbors is not None:
        nb = np.asarray(neighbors, dtype=np.int64)
        lane_side, source = np.stack((nb[:, 1], nb[:, 0]), -1), "from_map"  # (left, right) -> (right, left)
    else:
        lane_side, source = sumo_lane_neighbours(ids), "from_ids"
    if lane_side is not None:
        first = np.searchsorted(segs.lane_index, np.arange(len(ids)))
        n = np.bincount(segs.lane_index, minlength=len(ids))
        k = np.arange(Ls) - first[segs.lane_index]
        nb_lane = lane_side[segs.lane_index]  # [Ls, 2]
        has = nb_lane >= 0
        nl = np.where(has, nb_lane, 0)
        frac = (k[:, None] + 0.5) / n[segs.lane_index][:, None]
        cand = np.where(has, first[nl] + np.minimum((frac * n[nl]).astype(np.int64), n[nl] - 1), -1)
        offset, ok = _side_geometry(points, segs.width, np.arange(Ls), cand)
        ok &= np.where(np.arange(2) == LEFT, offset > 0, offset < 0)
        side = np.where(ok, cand, -1)
        counts[f"lane_neighbour_links_{source}"] = int(ok.sum())
        counts["lane_neighbour_links_rejected"] = int((has & ~ok).sum())
        return side, counts
    side = np.full((Ls, 2), -1, dtype=np.int64)
    mid = points[:, points.shape[1] // 2, :2].astype(np.float64)
    cx = np.clip(np.floor((mid[:, 0] - grid.origin[0]) / grid.cell).astype(np.int64), 0, grid.shape[0] - 1)
    cy = np.clip(np.floor((mid[:, 1] - grid.origin[1]) / grid.cell).astype(np.int64), 0, grid.shape[1] - 1)
    cand_all = grid.cand[cx * grid.shape[1] + cy].astype(np.int64)  # [Ls, C]
    chunk = 4096
    for a in range(0, Ls, chunk):  # bounded memory; vectorised within the chunk
        sl = slice(a, a + chunk)
        offset, ok = _side_geometry(points, segs.width, np.arange(Ls)[sl], cand_all[sl])
        side[sl] = _nearest_side(offset, ok, cand_all[sl])
    counts["lane_neighbour_links_geometric"] = int((side >= 0).sum())
    return side, counts
