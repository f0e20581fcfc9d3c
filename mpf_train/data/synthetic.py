"""Synthetic agent batches with known geometry, for tests and benchmarks.

Every agent drives at constant speed along a circular arc (curvature ``k``; ``k = 0`` is a
straight road) that passes through the agent-frame origin with heading 0. The arc is also the
agent's lane, split into consecutive segments that are linked as successors, with a parallel
neighbouring lane 3.5 m to the left (``lane_side``: the left neighbour of every segment of the
agent's lane; the segment at the agent is its right neighbour). Neighbours drive along the same arc ahead and behind.
"""
from __future__ import annotations

import torch

from models.batch import AgentBatch, STATE_DIM


def arc_points(s: torch.Tensor, k: torch.Tensor, lateral: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Points ``[..., 3]`` (x, y, heading) at arc length ``s`` on an arc of curvature ``k``
    starting at the origin with heading 0, offset ``lateral`` metres to the left."""
    k = torch.as_tensor(k, dtype=s.dtype).expand_as(s)
    small = k.abs() < 1e-6
    ks = k * s
    safe_k = torch.where(small, torch.ones_like(k), k)
    x = torch.where(small, s, torch.sin(ks) / safe_k)
    y = torch.where(small, 0.5 * k * s * s, (1 - torch.cos(ks)) / safe_k)
    heading = ks
    x = x - torch.sin(heading) * lateral
    y = y + torch.cos(heading) * lateral
    return torch.stack((x, y, heading), -1)


def states_from_positions(xy: torch.Tensor, heading: torch.Tensor, dt: float) -> torch.Tensor:
    """``[..., S, 2]`` positions and ``[..., S]`` headings -> ``[..., S, 8]`` states with
    backward-difference velocity / acceleration (first steps repeat the first difference)."""
    v = torch.diff(xy, dim=-2, prepend=xy[..., :1, :] - (xy[..., 1:2, :] - xy[..., :1, :])) / dt
    a = torch.diff(v, dim=-2, prepend=v[..., :1, :]) / dt
    return torch.cat((xy, v, a, torch.sin(heading)[..., None], torch.cos(heading)[..., None]), -1)


def make_synthetic_batch(
    batch_size: int = 8,
    num_hist: int = 5,
    horizon: int = 8,
    num_neighbors: int = 4,
    num_lanes: int = 6,
    lane_points: int = 20,
    dt: float = 0.5,
    curvature: float | torch.Tensor | None = None,
    speed: float | torch.Tensor | None = None,
    seed: int = 0,
) -> AgentBatch:
    """A batch of ``batch_size`` agents on arcs (see module doc). ``curvature`` / ``speed``
    default to random values in [-0.03, 0.03] 1/m and [4, 12] m/s."""
    g = torch.Generator().manual_seed(seed)
    B = batch_size
    k = (torch.rand(B, generator=g) * 0.06 - 0.03) if curvature is None else torch.as_tensor(curvature, dtype=torch.float32).expand(B).clone()
    v = (4 + 8 * torch.rand(B, generator=g)) if speed is None else torch.as_tensor(speed, dtype=torch.float32).expand(B).clone()

    tau = torch.arange(-num_hist + 1, horizon + 1, dtype=torch.float32) * dt  # [H+1+T]
    s = v[:, None] * tau[None]
    pts = arc_points(s, k[:, None])
    hist = states_from_positions(pts[:, :num_hist, :2], pts[:, :num_hist, 2], dt)
    fut = pts[:, num_hist:]

    # neighbours: on the same arc at +-15, 30, ... m, same speed
    M = num_neighbors
    offsets = torch.tensor([15.0 * (i // 2 + 1) * (1 if i % 2 == 0 else -1) for i in range(M)])
    ns = s[:, None, :num_hist] + offsets[None, :, None]
    npts = arc_points(ns, k[:, None, None])
    neigh_hist = states_from_positions(npts[..., :2], npts[..., 2], dt)

    # lanes: the agent's own arc split in segments of seg_len, plus a parallel lane on the left
    L, P = num_lanes, lane_points
    seg_len = 20.0
    n_own = max(L - 1, 1)
    starts = -20.0 + seg_len * torch.arange(n_own, dtype=torch.float32)
    u = torch.linspace(0, 1, P)
    ls = starts[:, None] + seg_len * u[None]  # [n_own, P]
    lanes = arc_points(ls[None].expand(B, -1, -1), k[:, None, None])
    succ = torch.full((B, L, 2), -1, dtype=torch.long)
    succ[:, : n_own - 1, 0] = torch.arange(1, n_own)
    if L > n_own:
        left = arc_points((starts[0] + (seg_len * n_own) * u)[None].expand(B, -1), k[:, None], 3.5)
        lanes = torch.cat((lanes, left[:, None]), 1)
    lane_mask = torch.ones(B, L, dtype=torch.bool)
    side = torch.full((B, L, 2), -1, dtype=torch.long)
    if L > n_own:
        side[:, :n_own, 1] = L - 1
        side[:, L - 1, 0] = min(1, n_own - 1)

    return AgentBatch(
        hist=hist,
        hist_mask=torch.ones(B, num_hist, dtype=torch.bool),
        fut=fut,
        fut_mask=torch.ones(B, horizon, dtype=torch.bool),
        agent_extent=torch.tensor([4.5, 1.8]).expand(B, 2).clone(),
        agent_type=torch.zeros(B, dtype=torch.long),
        neigh_hist=neigh_hist,
        neigh_hist_mask=torch.ones(B, M, num_hist, dtype=torch.bool),
        neigh_mask=torch.ones(B, M, dtype=torch.bool),
        neigh_extent=torch.tensor([4.5, 1.8]).expand(B, M, 2).clone(),
        neigh_type=torch.zeros(B, M, dtype=torch.long),
        lanes=lanes,
        lane_mask=lane_mask,
        lane_speed_limit=torch.full((B, L), 13.9),
        lane_width=torch.full((B, L), 3.5),
        lane_succ=succ,
        origin=torch.zeros(B, 3),
        recording=torch.zeros(B, dtype=torch.long),
        agent=torch.arange(B),
        t=torch.full((B,), num_hist - 1, dtype=torch.long),
        dt=dt,
        lane_side=side,
    )


__all__ = ["make_synthetic_batch", "arc_points", "states_from_positions", "STATE_DIM"]
