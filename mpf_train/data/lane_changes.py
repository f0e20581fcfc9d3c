"""Real lane changes in the tracks: which agent-steps move onto a neighbouring lane.

Every agent-step is matched to the lane segment it drives on: among the grid candidates of its
position (:func:`mpf_train.data.lanes.lane_candidates` with no forward offset), the segment
nearest to the agent's centre whose heading agrees within :data:`MATCH_MAX_HEADING` (rad), if
it lies within :data:`MATCH_MAX_DISTANCE` times the segment's lane width. A step is a *lane
change* when the agent was matched at the previous frame too and the source lane of its
segment (``lane_id``) is a neighbour (right or left, ``lane_side``) of the previous step's
lane: a pair of lanes that are neighbours somewhere along them. Moving to a successor, through
a junction or onto a fork's branch is no lane change; neither is a step where either frame has
no matched lane.

A sample ``(recording, agent, t)`` *changes lanes within the horizon* when one of its future
steps ``t + 1 .. t + T`` is a lane change (:func:`sample_lane_changes`): a ground-truth label
for the evaluation's slices (``results.json``'s ``lane_change`` slice), never a predictor input.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mpf_train.data.lanes import lane_candidates
from mpf_train.data.layout import AGENT_OFF, SPAN_FIRST, SPAN_LEN, SPAN_ROW

MATCH_MAX_HEADING = 0.6  # rad between the agent's heading and its lane's
MATCH_MAX_DISTANCE = 0.75  # lane widths from the lane's centre line


def match_lanes(xyh: np.ndarray, map_idx: np.ndarray, arrays: dict, chunk: int = 8192) -> np.ndarray:
    """``[n]`` the segment (pool index, -1 none) each pose ``xyh [n, 3]`` (map-relative m, rad;
    NaN rows unmatched) of map ``map_idx [n]`` drives on (see the module doc)."""
    points, width = arrays["lane_points"], arrays["lane_width"]
    n = len(xyh)
    out = np.full(n, -1, dtype=np.int64)
    sp = SimpleNamespace(lane_forward_offset=0.0)
    coarse = np.ascontiguousarray(points[..., :2], dtype=np.float32)
    for a in range(0, n, chunk):  # bounded memory; vectorised within the chunk
        q = np.asarray(xyh[a:a + chunk], dtype=np.float64)
        good = np.isfinite(q).all(-1)
        cand, _, _, ok = lane_candidates(np.where(good[:, None], q, 0.0), map_idx[a:a + chunk], arrays["maps"],
                                         arrays["grid_cand"], coarse, sp)
        poly = points[cand].astype(np.float64)  # [m, C, P, 3]
        pa, pb = poly[..., :-1, :2], poly[..., 1:, :2]
        seg = pb - pa
        rel = q[:, None, None, :2] - pa
        t = np.clip((rel * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(rel - t[..., None] * seg, axis=-1)  # [m, C, P - 1]
        j = d.argmin(-1)
        dist = np.take_along_axis(d, j[..., None], -1)[..., 0]
        ha = np.take_along_axis(poly[..., :-1, 2], j[..., None], -1)[..., 0]
        dh = np.abs(np.angle(np.exp(1j * (ha - q[:, None, 2]))))
        fit = ok & good[:, None] & (dh <= MATCH_MAX_HEADING) & (dist <= MATCH_MAX_DISTANCE * width[cand])
        score = np.where(fit, dist, np.inf)
        k = score.argmin(-1)
        hit = np.isfinite(score[np.arange(len(q)), k])
        out[a:a + chunk] = np.where(hit, cand[np.arange(len(q)), k], -1)
    return out


def neighbour_lane_pairs(arrays: dict) -> np.ndarray:
    """Sorted keys ``lane_a * n + lane_b`` of the lane pairs that are neighbours (both ways)."""
    side, lane_id = arrays["lane_side"], arrays["lane_id"].astype(np.int64)
    n = int(lane_id.max()) + 1 if len(lane_id) else 1
    s, c = np.nonzero(side >= 0)
    a, b = lane_id[s], lane_id[side[s, c]]
    return np.unique(np.concatenate((a * n + b, b * n + a)))


def track_lane_changes(arrays: dict) -> np.ndarray:
    """``[rows]`` bool per track row (see the module doc), from the split's ``track``,
    ``agent_span``, ``rec`` and lane arrays."""
    track, span, rec = arrays["track"], arrays["agent_span"], arrays["rec"]
    rows = len(track)
    if rows == 0 or len(arrays["lane_points"]) == 0:
        return np.zeros(rows, dtype=bool)
    agents_per_rec = rec[:, 1]
    map_of_agent = np.repeat(rec[:, 3], agents_per_rec)
    map_of_row = np.repeat(map_of_agent, span[:, 1])  # spans are laid out in agent order
    seg = match_lanes(track[:, :3], map_of_row, arrays)
    lane_id = arrays["lane_id"].astype(np.int64)
    lane = np.where(seg >= 0, lane_id[np.maximum(seg, 0)], -1)
    n = int(lane_id.max()) + 1
    prev = np.full(rows, -1, dtype=np.int64)
    prev[1:] = lane[:-1]
    first_row = np.zeros(rows, dtype=bool)
    first_row[span[span[:, 1] > 0, 2]] = True
    prev[first_row] = -1  # a span's first row has no previous frame of the same agent
    moved = (lane >= 0) & (prev >= 0) & (lane != prev)
    pairs = neighbour_lane_pairs(arrays)
    out = np.zeros(rows, dtype=bool)
    out[moved] = np.isin(prev[moved] * n + lane[moved], pairs)
    return out


def sample_lane_changes(split, ids: np.ndarray) -> np.ndarray:
    """``[B]`` bool: the samples ``ids`` (rows of the split's ``samples``) change lanes within the
    horizon (a lane-change step among their future frames ``t + 1 .. t + T``)."""
    return samples_lane_changes(split.arrays, np.asarray(ids, dtype=np.int64), split.params.horizon)


def samples_lane_changes(arr: dict, ids: np.ndarray, horizon: int) -> np.ndarray:
    """:func:`sample_lane_changes` on a split's arrays (``arr["track_lane_change"]`` included)."""
    smp = arr["samples"][ids].astype(np.int64)
    g = arr["rec"][smp[:, 0], AGENT_OFF] + smp[:, 1]
    span = arr["agent_span"][g]
    k = (smp[:, 2] - span[:, SPAN_FIRST])[:, None] + np.arange(1, horizon + 1)[None]
    inside = (k >= 0) & (k < span[:, SPAN_LEN, None])
    rows = span[:, SPAN_ROW, None] + np.clip(k, 0, np.maximum(span[:, SPAN_LEN, None] - 1, 0))
    flags = arr["track_lane_change"]
    return (flags[np.minimum(rows, max(len(flags) - 1, 0))] & inside).any(-1)
