"""Agent-centric samples assembled from the store, vectorised over the whole batch.

A sample ``(recording, agent, t)`` becomes one row of an :class:`models.batch.AgentBatch`:
history (``H + 1`` steps ending at t), the future (``T`` steps), the ``M`` nearest neighbours
present at t within ``neighbor_radius`` (with their histories and extents) and the ``L``
nearest lane segments among those within ``lane_radius`` of a point ``lane_forward_offset``
ahead of the agent (distances to a segment's points at most ~5 m apart, i.e. within ~2.5 m,
which is all a radius test and a nearest-first order need), all in the agent frame at t. Velocities and accelerations are backward
differences of past positions: nothing after t enters any input. ``origin`` is the agent's
pose at t relative to its map's offset (world = origin + ``split["maps"][map, OX:OY + 1]``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.batch import AgentBatch
from geometry.frames import world_to_agent, wrap_angle
from mpf_train.data.raw import DataError
from mpf_train.data.lane_changes import sample_lane_changes
from mpf_train.data.lanes import coarse_lane_points, lane_candidates, min_last
from mpf_train.data.store import AGENT_OFF, FRAME_OFF, MAP_COL, SPAN_FIRST, SPAN_LEN, SPAN_ROW, StoreSplit


@dataclass
class SampleParams:
    """max_neighbors M, neighbor_radius (m), max_lanes L."""

    max_neighbors: int = 16
    neighbor_radius: float = 30.0
    max_lanes: int = 48

    def __post_init__(self) -> None:
        if self.max_neighbors < 0 or self.max_lanes < 0 or self.neighbor_radius <= 0:
            raise DataError(f"invalid sample params: {self}")


def _state_channels(trk: np.ndarray, dt: float, inside: np.ndarray | None = None):
    """:func:`states_from_track` as separate channels ``x, y, vx, vy, ax, ay, heading`` and
    ``present``, each ``[..., K - 2]`` (NumPy is slow on a trailing axis of 2: every operation
    here runs on whole channels). ``inside [..., K]``: rows to use (others count as absent)."""
    x, y, h, spd = trk[..., 0], trk[..., 1], trk[..., 2], trk[..., 3]
    pos = np.isfinite(x) & np.isfinite(y) & np.isfinite(h)  # a position and a heading
    if inside is not None:
        pos &= inside
    zero = np.float32(0)
    x, y, h = np.where(pos, x, zero), np.where(pos, y, zero), np.where(pos, h, zero)
    both = pos[..., 1:] & pos[..., :-1]
    s1 = spd[..., 1:]
    s_known = np.isfinite(s1)
    s1 = np.where(s_known, s1, zero)
    h1 = h[..., 1:]
    fdt = np.float32(dt)
    vx = np.where(both, (x[..., 1:] - x[..., :-1]) / fdt, s1 * np.cos(h1))  # frames 1..K-1
    vy = np.where(both, (y[..., 1:] - y[..., :-1]) / fdt, s1 * np.sin(h1))
    known = pos[..., 1:] & (both | s_known)  # frames 1..K-1 with a velocity
    vx, vy = np.where(known, vx, zero), np.where(known, vy, zero)
    k2 = known[..., :-1] & known[..., 1:]  # frames 2..K-1
    ax = np.where(k2, (vx[..., 1:] - vx[..., :-1]) / fdt, zero)
    ay = np.where(k2, (vy[..., 1:] - vy[..., :-1]) / fdt, zero)
    return x[..., 2:], y[..., 2:], vx[..., 1:], vy[..., 1:], ax, ay, h[..., 2:], known[..., 1:]


def states_from_track(trk: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """World states from raw track rows (NumPy, float32).

    ``trk [..., K, 4]`` (x, y, heading, speed; NaN where absent) over K consecutive frames ->
    ``state [..., K - 2, 6]`` (x, y, vx, vy, ax, ay; world frame) and ``present [..., K - 2]``
    for the last K - 2 frames. Velocity at frame k: ``(p_k - p_{k-1}) / dt`` when both are
    present, else (first frame of a track) the recorded speed along the heading; where that
    speed is unknown (NaN) the frame is masked (``present`` False: its velocity is unknown).
    Acceleration: ``(v_k - v_{k-1}) / dt`` when frame k - 1 has a velocity, else 0. Only
    frames <= k are used.
    """
    *ch, _, present = _state_channels(trk, dt)
    return np.stack(ch, -1), present


def to_agent_frame(channels, origin: np.ndarray) -> np.ndarray:
    """:func:`_state_channels` output (world frame) -> agent-frame 8-channel states ``[..., 8]``
    (x, y, vx, vy, ax, ay, sin, cos of the relative heading; zeros where not present).
    ``origin [..., 3]`` broadcasts against the channels' leading dims."""
    x, y, vx, vy, ax, ay, h, mask = channels
    oh = origin[..., 2]
    c, s = np.cos(oh), np.sin(oh)
    out = np.empty(mask.shape + (8,), dtype=np.float32)
    dx, dy = x - origin[..., 0], y - origin[..., 1]
    out[..., 0] = c * dx + s * dy
    out[..., 1] = c * dy - s * dx
    out[..., 2] = c * vx + s * vy
    out[..., 3] = c * vy - s * vx
    out[..., 4] = c * ax + s * ay
    out[..., 5] = c * ay - s * ax
    rel = h - oh
    out[..., 6] = np.sin(rel)
    out[..., 7] = np.cos(rel)
    out[~mask] = 0.0
    return out


def _packed(fields: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Tensors that are views into one buffer per dtype: a DataLoader worker then hands the
    main process 3 shared-memory storages per batch instead of 20."""
    out: dict[str, torch.Tensor] = {}
    by_dtype: dict[np.dtype, list[str]] = {}
    for name, arr in fields.items():
        by_dtype.setdefault(np.dtype(arr.dtype), []).append(name)
    for dtype, names in by_dtype.items():
        buf = np.empty(sum(fields[n].size for n in names), dtype=dtype)
        flat = torch.from_numpy(buf)
        offset = 0
        for n in names:
            size = fields[n].size
            buf[offset : offset + size] = fields[n].ravel()
            out[n] = flat[offset : offset + size].view(fields[n].shape)
            offset += size
    return out


def _to_batch(fields: dict[str, np.ndarray], dt: float) -> AgentBatch:
    """The :class:`AgentBatch` of the NumPy ``fields``; in a DataLoader worker its tensors
    are views into one buffer per dtype (:func:`_packed`)."""
    if torch.utils.data.get_worker_info() is not None:
        return AgentBatch(**_packed(fields), dt=dt)
    return AgentBatch(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in fields.items()}, dt=dt)


class SampleAssembler:
    """Builds :class:`AgentBatch` rows for sample ids of one store split."""

    def __init__(self, split: StoreSplit, params: SampleParams | None = None) -> None:
        self.split = split
        self.params = params or SampleParams()
        self.store_params = split.params

    def __len__(self) -> int:
        return self.split.num_samples

    def assemble(self, ids) -> AgentBatch:
        """The :class:`AgentBatch` of the samples ``ids [B]`` (rows of the split's ``samples``):
        the agent's history and future (:meth:`_agent_track`), its neighbours at t
        (:meth:`_neighbours`) and the lanes near it (:meth:`_lanes`), all in the agent frame at t."""
        ids = np.asarray(ids, dtype=np.int64)
        arr = self.split.arrays
        dt = self.split.dt
        smp = arr["samples"][ids].astype(np.int64)
        r, a, t = smp[:, 0], smp[:, 1], smp[:, 2]
        rec = arr["rec"][r]
        gagent = rec[:, AGENT_OFF]
        cur, origin, hist, present, fut, fut_mask = self._agent_track(gagent + a, t)
        nvalid, neigh_hist, npresent, neigh_extent, neigh_type = self._neighbours(rec, gagent, a, t, origin)
        lanes, lane_mask, lane_speed, lane_width, lane_succ, lane_side = self._lanes(cur, rec[:, MAP_COL].astype(np.int64), origin)
        fields = dict(
            hist=hist,
            hist_mask=present,
            fut=fut,
            fut_mask=fut_mask,
            agent_extent=arr["agent_extent"][gagent + a],
            agent_type=arr["agent_type"][gagent + a].astype(np.int64),
            neigh_hist=neigh_hist,
            neigh_hist_mask=npresent,
            neigh_mask=nvalid,
            neigh_extent=neigh_extent,
            neigh_type=neigh_type,
            lanes=lanes,
            lane_mask=lane_mask,
            lane_speed_limit=lane_speed,
            lane_width=lane_width,
            lane_succ=lane_succ,
            origin=origin,
            lane_side=lane_side,
            lane_change=self._lane_change(ids),
            recording=r,
            agent=a,
            t=t,
        )
        return _to_batch(fields, dt)

    def _agent_track(self, g: np.ndarray, t: np.ndarray):
        """History and future of the agents ``g [B]`` (split-global agent index) around frame
        ``t [B]``, read with 2 extra past frames for velocity / acceleration. Returns the raw
        track row at t ``cur [B, 4]`` (x, y, heading, speed; map-relative), ``origin [B, 3]``
        (pose at t, relative to the map offset), ``hist [B, H + 1, 8]`` and ``hist_mask
        [B, H + 1]`` (:func:`to_agent_frame`), ``fut [B, T, 3]`` (x, y, heading in the agent
        frame; 0 where absent) and ``fut_mask [B, T]``."""
        arr, dt = self.split.arrays, self.split.dt
        H, T = self.store_params.history_steps, self.store_params.horizon
        track = arr["track"]
        last_row = max(len(track) - 1, 0)
        span = arr["agent_span"][g]  # [B, 3]
        steps = np.arange(-H - 2, T + 1)
        k = (t - span[:, SPAN_FIRST])[:, None] + steps[None]  # frame - first frame of the span
        inside = (k >= 0) & (k < span[:, SPAN_LEN, None])
        rows = np.minimum(span[:, SPAN_ROW, None] + np.clip(k, 0, span[:, SPAN_LEN, None] - 1), last_row)
        trk = track[rows]
        trk[~inside] = np.nan
        origin = trk[:, H + 2, :3].copy()  # [B, 3] pose at t (relative to the map offset)
        ch = _state_channels(trk[:, : H + 3], dt)
        present = ch[-1]
        hist = to_agent_frame(ch, origin[:, None])
        fut_raw = trk[:, H + 3 :]
        fut_mask = np.isfinite(fut_raw[..., :3]).all(-1)
        fut_xy = world_to_agent(np.nan_to_num(fut_raw[..., :2]), origin[:, None])
        fut_h = wrap_angle(np.nan_to_num(fut_raw[..., 2]) - origin[:, None, 2])
        fut = np.where(fut_mask[..., None], np.concatenate((fut_xy, fut_h[..., None]), -1), np.float32(0))
        return trk[:, H + 2], origin, hist, present, fut, fut_mask

    def _neighbours(self, rec: np.ndarray, gagent: np.ndarray, a: np.ndarray, t: np.ndarray, origin: np.ndarray):
        """The ``M`` nearest neighbours present at t (:meth:`_nearest_neighbours`) with their
        histories (:meth:`_neighbour_histories`), extents and types. ``rec [B, 5]`` the
        samples' ``rec`` rows, ``gagent [B]`` their recordings' first agent, ``a, t [B]``
        recording-local agent and frame, ``origin [B, 3]``. Returns ``neigh_mask [B, M]``,
        ``neigh_hist [B, M, H + 1, 8]``, ``neigh_hist_mask [B, M, H + 1]``, ``neigh_extent
        [B, M, 2]`` (m) and ``neigh_type [B, M]`` (0 where the slot is empty)."""
        arr = self.split.arrays
        nb, nvalid = self._nearest_neighbours(rec, a, t, origin)
        neigh_hist, npresent = self._neighbour_histories(gagent, nb, nvalid, t, origin)
        neigh_extent = arr["agent_extent"][gagent[:, None] + nb] * nvalid[..., None]
        neigh_type = arr["agent_type"][gagent[:, None] + nb].astype(np.int64) * nvalid
        return nvalid, neigh_hist, npresent, neigh_extent, neigh_type

    def _nearest_neighbours(self, rec: np.ndarray, a: np.ndarray, t: np.ndarray, origin: np.ndarray):
        """The agents present at frame ``t [B]`` of each sample's recording other than ``a [B]``,
        nearest first, within ``neighbor_radius`` m of ``origin [B, 3]``: ``nb [B, M]``
        (recording-local agent, 0 in empty slots) and ``nvalid [B, M]``."""
        arr, P = self.split.arrays, self.params
        M = P.max_neighbors
        B = len(a)
        fptr = arr["frame_ptr"]
        f0 = fptr[rec[:, FRAME_OFF] + t]
        cnt = fptr[rec[:, FRAME_OFF] + t + 1] - f0
        amax = max(int(cnt.max()) if B else 0, 1)
        slot = np.arange(amax)
        fa = arr["frame_agents"]
        fidx = np.minimum(f0[:, None] + slot, len(fa) - 1)
        cand = fa[fidx].astype(np.int64)
        ok = (slot[None] < cnt[:, None]) & (cand != a[:, None])
        cpos = arr["frame_xy"][fidx]  # [B, amax, 2] positions at t
        dx = cpos[..., 0] - origin[:, 0, None]
        dy = cpos[..., 1] - origin[:, 1, None]
        d = np.sqrt(dx * dx + dy * dy)
        d = np.where(ok & (d <= P.neighbor_radius), d, np.inf)
        if M <= 0:
            return np.zeros((B, 0), dtype=np.int64), np.zeros((B, 0), dtype=bool)
        k_nb = min(M, amax)
        part = np.argpartition(d, k_nb - 1, axis=1)[:, :k_nb] if amax > k_nb else np.broadcast_to(slot, (B, amax)).copy()
        order = np.take_along_axis(part, np.argsort(np.take_along_axis(d, part, 1), axis=1), 1)
        nb = np.take_along_axis(cand, order, 1)
        nvalid = np.isfinite(np.take_along_axis(d, order, 1))
        if k_nb < M:
            pad = M - k_nb
            nb = np.pad(nb, ((0, 0), (0, pad)))
            nvalid = np.pad(nvalid, ((0, 0), (0, pad)))
        return nb, nvalid

    def _neighbour_histories(self, gagent: np.ndarray, nb: np.ndarray, nvalid: np.ndarray, t: np.ndarray,
                             origin: np.ndarray):
        """Histories of the neighbours ``nb [B, M]`` (occupied slots ``nvalid [B, M]`` only,
        most of the M slots being empty, scattered back) up to frame ``t [B]``, in the frame of
        ``origin [B, 3]``: ``neigh_hist [B, M, H + 1, 8]`` and ``neigh_hist_mask [B, M, H + 1]``."""
        arr, dt = self.split.arrays, self.split.dt
        H, M = self.store_params.history_steps, self.params.max_neighbors
        track = arr["track"]
        last_row = max(len(track) - 1, 0)
        B = len(t)
        bi, si = np.nonzero(nvalid)  # [n] occupied (sample, slot)
        nspan = arr["agent_span"][gagent[bi] + nb[bi, si]]  # [n, 3]
        nk = (t[bi] - nspan[:, SPAN_FIRST])[:, None] + np.arange(-H - 2, 1)[None]  # [n, H+3]
        ninside = (nk >= 0) & (nk < nspan[:, SPAN_LEN, None])
        nrows = np.minimum(nspan[:, SPAN_ROW, None] + np.clip(nk, 0, np.maximum(nspan[:, SPAN_LEN, None] - 1, 0)), last_row)
        nch = _state_channels(track[nrows], dt, ninside)  # rows outside a span are clipped into it: masked by ninside
        npresent = np.zeros((B, M, H + 1), dtype=bool)
        npresent[bi, si] = nch[-1]
        neigh_hist = np.zeros((B, M, H + 1, 8), dtype=np.float32)
        neigh_hist[bi, si] = to_agent_frame(nch, origin[bi, None])
        return neigh_hist, npresent

    def _coarse_lanes(self) -> np.ndarray:
        if getattr(self, "_coarse", None) is None:
            self._coarse = coarse_lane_points(self.split.arrays["lane_points"], self.store_params.segment_length)
        return self._coarse

    def _lanes(self, cur: np.ndarray, map_idx: np.ndarray, origin: np.ndarray):
        sp, L = self.store_params, self.params.max_lanes
        arr = self.split.arrays
        B = len(cur)
        Pp = sp.lane_points
        S = arr["lane_succ"].shape[1]
        if L == 0:
            z = np.zeros
            return (z((B, 0, Pp, 3), np.float32), z((B, 0), bool), z((B, 0), np.float32), z((B, 0), np.float32),
                    np.full((B, 0, S), -1, np.int64), np.full((B, 0, 2), -1, np.int64))
        candc, coarse, dq, cok = lane_candidates(cur, map_idx, arr["maps"], arr["grid_cand"], self._coarse_lanes(), sp)
        dax = coarse[..., 0] - cur[:, None, None, 0].astype(np.float32)
        day = coarse[..., 1] - cur[:, None, None, 1].astype(np.float32)
        da = np.where(cok & (dq <= sp.lane_radius**2), min_last(dax * dax + day * day), np.inf)
        C = candc.shape[1]
        k = min(L, C)
        part = np.argpartition(da, k - 1, axis=1)[:, :k] if C > k else np.broadcast_to(np.arange(C), (B, C)).copy()
        order = np.take_along_axis(part, np.argsort(np.take_along_axis(da, part, 1), axis=1), 1)
        sel = np.take_along_axis(candc, order, 1)
        valid = np.isfinite(np.take_along_axis(da, order, 1))
        lpts = np.asarray(arr["lane_points"][sel])  # [B, k, P, 3]
        if k < L:
            pad = L - k
            sel = np.pad(sel, ((0, 0), (0, pad)))
            valid = np.pad(valid, ((0, 0), (0, pad)))
            lpts = np.pad(lpts, ((0, 0), (0, pad), (0, 0), (0, 0)))
        # successors and the neighbours on the right and the left: [B, L, S + 2] pool indices (-1 none)
        succ_g = np.concatenate((arr["lane_succ"][sel], arr["lane_side"][sel]), -1)
        # successor segments -> slots of this sample's lane set (-1 if not selected): keys
        # row * n_pool + segment, sorted within each row (so globally), looked up by bisection
        n_pool = len(arr["lane_points"]) + 1
        row = np.arange(B, dtype=np.int64)[:, None]
        keys = np.where(valid, sel, -1)
        slot_of = np.argsort(keys, axis=1)
        sorted_keys = (np.take_along_axis(keys, slot_of, 1) + row * n_pool).ravel()
        has = succ_g >= 0
        look = (row[:, :, None] * n_pool + succ_g)[has]
        pos = np.minimum(np.searchsorted(sorted_keys, look), max(len(sorted_keys) - 1, 0))
        succ = np.full(succ_g.shape, -1, dtype=np.int64)
        succ[has] = np.where(sorted_keys[pos] == look, slot_of.ravel()[pos], -1)
        succ = np.where(valid[:, :, None], succ, -1)
        lanes = np.empty(lpts.shape, dtype=np.float32)
        # channel by channel (NumPy is slow on a trailing axis of 2): x, y into the agent frame
        h = origin[:, 2].astype(np.float32)
        c, sn = np.cos(h)[:, None, None], np.sin(h)[:, None, None]
        dx = lpts[..., 0] - origin[:, 0, None, None]
        dy = lpts[..., 1] - origin[:, 1, None, None]
        lanes[..., 0] = c * dx + sn * dy
        lanes[..., 1] = c * dy - sn * dx
        lanes[..., 2] = wrap_angle(lpts[..., 2] - h[:, None, None])
        lanes[~valid] = 0.0
        speed = arr["lane_speed"][sel] * valid
        width = arr["lane_width"][sel] * valid
        return lanes, valid, speed, width, succ[..., :S], succ[..., S:]

    def _lane_change(self, ids: np.ndarray) -> np.ndarray:
        """``[B]`` the samples' agents change lanes within the horizon (ground truth for the
        evaluation's slices: :func:`mpf_train.data.lane_changes.sample_lane_changes`)."""
        return sample_lane_changes(self.split, ids)
