"""Agent-centric samples assembled from the store, vectorised over the whole batch.

A sample ``(recording, agent, t)`` becomes one row of an :class:`models.batch.AgentBatch`:
history (``H + 1`` steps ending at t), the future (``T`` steps), the ``M`` nearest neighbours
present at t within ``neighbor_radius`` (with their histories and extents) and the ``L``
nearest lane segments among those within ``lane_radius`` of a point ``lane_forward_offset``
ahead of the agent (distances to a segment's points at most ~5 m apart, i.e. within ~2.5 m,
which is all a radius test and a nearest-first order need), all in the agent frame at t. Velocities and accelerations are backward
differences of past positions: nothing after t enters any input.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.batch import AgentBatch
from models.geometry import rotate, world_to_agent, wrap_angle
from mpf_train.data.raw import DataError
from mpf_train.data.store import (
    A_COL, AGENT_OFF, CELL, CELL_OFF, FRAME_OFF, GRID_OFF, MAP_COL, NX, NY, T_COL, X0, Y0, StoreSplit,
)


@dataclass
class SampleParams:
    """max_neighbors M, neighbor_radius (m), max_lanes L."""

    max_neighbors: int = 16
    neighbor_radius: float = 30.0
    max_lanes: int = 48

    def __post_init__(self) -> None:
        if self.max_neighbors < 0 or self.max_lanes < 0 or self.neighbor_radius <= 0:
            raise DataError(f"invalid sample params: {self}")


def states_from_track(trk: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """World states from raw track rows (NumPy, float32).

    ``trk [..., K, 4]`` (x, y, heading, speed; NaN where absent) over K consecutive frames ->
    ``state [..., K - 2, 6]`` (x, y, vx, vy, ax, ay; world frame) and ``present [..., K - 2]``
    for the last K - 2 frames. Velocity at frame k: ``(p_k - p_{k-1}) / dt`` when both are
    present, else (first frame of a track) the recorded speed along the heading; acceleration:
    ``(v_k - v_{k-1}) / dt`` when frame k - 1 is present, else 0. Only frames <= k are used.
    """
    present = np.isfinite(trk).all(-1)
    p = np.nan_to_num(trk[..., :2])
    heading = np.nan_to_num(trk[..., 2])
    speed = np.nan_to_num(trk[..., 3])
    both = present[..., 1:] & present[..., :-1]
    diff_v = (p[..., 1:, :] - p[..., :-1, :]) / np.float32(dt)
    own_v = speed[..., 1:, None] * np.stack((np.cos(heading[..., 1:]), np.sin(heading[..., 1:])), -1)
    v = np.where(both[..., None], diff_v, own_v)  # frames 1..K-1
    v = np.where(present[..., 1:, None], v, np.float32(0))
    acc = (v[..., 1:, :] - v[..., :-1, :]) / np.float32(dt)  # frames 2..K-1
    acc = np.where(present[..., 1:-1, None] & present[..., 2:, None], acc, np.float32(0))
    state = np.concatenate((p[..., 2:, :], v[..., 1:, :], acc), -1)
    return state, present[..., 2:]


def to_agent_frame(state: np.ndarray, heading: np.ndarray, mask: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World ``state [..., 6]`` + ``heading [...]`` -> agent-frame 8-channel states (zeros where
    ``mask`` is False). ``origin`` broadcasts against the leading dims of ``state[..., 0]``."""
    xy = world_to_agent(state[..., :2], origin)
    v = rotate(state[..., 2:4], -origin[..., 2])
    a = rotate(state[..., 4:6], -origin[..., 2])
    h = wrap_angle(heading - origin[..., 2])
    out = np.concatenate((xy, v, a, np.sin(h)[..., None], np.cos(h)[..., None]), -1)
    return np.where(mask[..., None], out, np.float32(0)).astype(np.float32, copy=False)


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
    return cand, pts, _min_last(dqx * dqx + dqy * dqy), ok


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


def _min_last(a: np.ndarray) -> np.ndarray:
    """``a.min(-1)`` for a short last axis (NumPy reduces short trailing axes slowly)."""
    out = np.minimum(a[..., 0], a[..., 1])
    for i in range(2, a.shape[-1]):
        np.minimum(out, a[..., i], out=out)
    return out


class SampleAssembler:
    """Builds :class:`AgentBatch` rows for sample ids of one store split."""

    def __init__(self, split: StoreSplit, params: SampleParams | None = None) -> None:
        self.split = split
        self.params = params or SampleParams()
        self.store_params = split.params

    def __len__(self) -> int:
        return self.split.num_samples

    def assemble(self, ids) -> AgentBatch:
        ids = np.asarray(ids, dtype=np.int64)
        sp, P = self.store_params, self.params
        arr = self.split.arrays
        dt = self.split.dt
        H, T = sp.history_steps, sp.horizon
        smp = arr["samples"][ids].astype(np.int64)
        r, a, t = smp[:, 0], smp[:, 1], smp[:, 2]
        rec = arr["rec"][r]
        cell_off, Tr, Ar = rec[:, CELL_OFF], rec[:, T_COL], rec[:, A_COL]
        B = len(ids)

        # ---- agent history + future (2 extra past frames for velocity / acceleration)
        steps = np.arange(-H - 2, T + 1)
        tt = t[:, None] + steps[None]
        inside = (tt >= 0) & (tt < Tr[:, None])
        ttc = np.clip(tt, 0, Tr[:, None] - 1)
        cells = cell_off[:, None] + ttc * Ar[:, None] + a[:, None]
        trk = arr["track"][cells]
        trk[~inside] = np.nan
        origin = trk[:, H + 2, :3].copy()  # [B, 3] world pose at t
        state, present = states_from_track(trk[:, : H + 3], dt)
        hist = to_agent_frame(state, np.nan_to_num(trk[:, 2 : H + 3, 2]), present, origin[:, None])
        fut_raw = trk[:, H + 3 :]
        fut_mask = np.isfinite(fut_raw).all(-1)
        fut_xy = world_to_agent(np.nan_to_num(fut_raw[..., :2]), origin[:, None])
        fut_h = wrap_angle(np.nan_to_num(fut_raw[..., 2]) - origin[:, None, 2])
        fut = np.where(fut_mask[..., None], np.concatenate((fut_xy, fut_h[..., None]), -1), np.float32(0))

        # ---- neighbours present at t: nearest first within the radius
        M = P.max_neighbors
        fptr = arr["frame_ptr"]
        f0 = fptr[rec[:, FRAME_OFF] + t]
        cnt = fptr[rec[:, FRAME_OFF] + t + 1] - f0
        amax = max(int(cnt.max()) if B else 0, 1)
        slot = np.arange(amax)
        fa = arr["frame_agents"]
        cand = fa[np.clip(f0[:, None] + slot, 0, len(fa) - 1)].astype(np.int64)
        ok = (slot[None] < cnt[:, None]) & (cand != a[:, None])
        cpos = arr["track"][cell_off[:, None] + t[:, None] * Ar[:, None] + cand][..., :2]
        d = np.linalg.norm(cpos - trk[:, H + 2, None, :2], axis=-1)
        d = np.where(ok & (d <= P.neighbor_radius), d, np.inf)
        if M > 0:
            k = min(M, amax)
            part = np.argpartition(d, k - 1, axis=1)[:, :k] if amax > k else np.broadcast_to(slot, (B, amax)).copy()
            order = np.take_along_axis(part, np.argsort(np.take_along_axis(d, part, 1), axis=1), 1)
            nb = np.take_along_axis(cand, order, 1)
            nvalid = np.isfinite(np.take_along_axis(d, order, 1))
            if k < M:
                pad = M - k
                nb = np.pad(nb, ((0, 0), (0, pad)))
                nvalid = np.pad(nvalid, ((0, 0), (0, pad)))
        else:
            nb = np.zeros((B, 0), dtype=np.int64)
            nvalid = np.zeros((B, 0), dtype=bool)
        hsteps = ttc[:, : H + 3]
        ncells = cell_off[:, None, None] + hsteps[:, None, :] * Ar[:, None, None] + nb[:, :, None]
        ntrk = arr["track"][ncells]  # [B, M, H+3, 4]
        ntrk[~(nvalid[:, :, None] & inside[:, None, : H + 3])] = np.nan
        nstate, npresent = states_from_track(ntrk, dt)
        neigh_hist = to_agent_frame(nstate, np.nan_to_num(ntrk[..., 2:, 2]), npresent, origin[:, None, None])
        gagent = rec[:, AGENT_OFF]
        neigh_extent = arr["agent_extent"][gagent[:, None] + nb] * nvalid[..., None]
        neigh_type = arr["agent_type"][gagent[:, None] + nb].astype(np.int64) * nvalid

        # ---- lanes near the point ahead of the agent, nearest to the agent first
        lanes, lane_mask, lane_speed, lane_width, lane_succ = self._lanes(trk[:, H + 2], rec[:, MAP_COL].astype(np.int64), origin)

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
            recording=r,
            agent=a,
            t=t,
        )
        if torch.utils.data.get_worker_info() is not None:
            return AgentBatch(**_packed(fields), dt=dt)
        return AgentBatch(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in fields.items()}, dt=dt)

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
            return z((B, 0, Pp, 3), np.float32), z((B, 0), bool), z((B, 0), np.float32), z((B, 0), np.float32), np.full((B, 0, S), -1, np.int64)
        candc, coarse, dq, cok = lane_candidates(cur, map_idx, arr["maps"], arr["grid_cand"], self._coarse_lanes(), sp)
        dax = coarse[..., 0] - cur[:, None, None, 0].astype(np.float32)
        day = coarse[..., 1] - cur[:, None, None, 1].astype(np.float32)
        da = np.where(cok & (dq <= sp.lane_radius**2), _min_last(dax * dax + day * day), np.inf)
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
        succ_g = arr["lane_succ"][sel].astype(np.int64)  # [B, L, S]
        # successor segments -> slots of this sample's lane set (-1 if not selected)
        n_pool = len(arr["lane_points"]) + 1
        row = np.arange(B)[:, None]
        keys = np.where(valid, row * n_pool + sel, -1).ravel()
        order_k = np.argsort(keys, kind="stable")
        sorted_keys = keys[order_k]
        look = np.where(succ_g >= 0, row[:, :, None] * n_pool + succ_g, -2).ravel()
        pos = np.clip(np.searchsorted(sorted_keys, look), 0, len(sorted_keys) - 1)
        found = sorted_keys[pos] == look
        succ = np.where(found, order_k[pos] % max(L, 1), -1).reshape(succ_g.shape)
        succ = np.where(valid[:, :, None], succ, -1)
        lanes = np.empty(lpts.shape, dtype=np.float32)
        lanes[..., :2] = world_to_agent(lpts[..., :2], origin[:, None, None])
        lanes[..., 2] = wrap_angle(lpts[..., 2] - origin[:, None, None, 2])
        lanes[~valid] = 0.0
        speed = arr["lane_speed"][sel] * valid
        width = arr["lane_width"][sel] * valid
        return lanes, valid, speed, width, succ
